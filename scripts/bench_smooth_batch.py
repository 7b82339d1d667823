"""`scripts/bench-smooth-batch`: the batch speed of `expert-smooth` in two trees, back to back.

One batch of expert-smooth runs (the bench's cases: the expert PID with error-domain smoothing,
Table 1, seeded random flights; R robots x S control periods, on one core) timed in the tree
of a commit BEFORE (default 11f73a1: before the related work's controllers and smoothings, as
a `git worktree` in /tmp) and in this tree, each in its own process (its own sim/, its own
numba cache: compilation is a warm-up, not timed). The processes alternate (before, after,
after, before, ...) so that a change of the machine's load falls on both; each process reports
the best of its repetitions, each tree the median of its processes' (one quiet moment of a
shared machine does not make the figure), and after / before is the ratio of those medians,
with each round's ratio beside it. Both must end with the same metrics, bit for bit (the
paper's controllers run the code they ran).
Not a test: figures for docs/study.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BEFORE = "11f73a1"

TIMER = r"""
import hashlib, json, sys, time
import numpy as np
import kb, sim
from sim.controllers import expert_smooth
from sim.engine import Batch, Case
from sim.target import random_motion

robots, steps, reps = (int(a) for a in sys.argv[1:4])
table = kb.default_document().to_table()
ctl = expert_smooth(table)
cases = [Case(random_motion(i), ctl, seed=i, duration_s=steps * 0.02) for i in range(robots)]
Batch(cases[:4], parallel=False).run(10)  # compile, or load the cache: not timed
times, digest = [], ""
for _ in range(reps):
    batch = Batch(cases, parallel=False)
    t0 = time.perf_counter()
    metrics = batch.run(steps, chunk_steps=steps)
    times.append(time.perf_counter() - t0)
    digest = hashlib.sha256(repr([m.to_dict() for m in metrics]).encode()).hexdigest()
print(json.dumps({"sim": sim.__file__, "times_s": times, "digest": digest}))
"""


def _worktree(rev: str) -> Path:
    """A checkout of rev in /tmp (made once, kept for the next run)."""
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], check=True,
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    path = Path("/tmp") / f"expertpid-{commit}"
    if not (path / "sim").is_dir():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), commit],
                       check=True, capture_output=True)  # fmt: skip
    return path


def _time(tree: Path, robots: int, steps: int, reps: int) -> dict[str, object]:
    env = {**os.environ, "PYTHONPATH": str(tree), "NUMBA_NUM_THREADS": "1"}
    env.pop("NUMBA_CACHE_DIR", None)  # each tree keeps its own compiled code, keyed by its sim/
    argv = [sys.executable, "-c", TIMER, str(robots), str(steps), str(reps)]
    out = subprocess.run(argv, cwd=tree, env=env, check=True, capture_output=True, text=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    if not str(result["sim"]).startswith(str(tree)):
        raise SystemExit(f"{tree}: imported sim from {result['sim']}, not from the tree")
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default=BEFORE, help=f"the commit before (default {BEFORE})")
    ap.add_argument("--robots", type=int, default=2000, help="robots in the batch (2000)")
    ap.add_argument("--steps", type=int, default=1000, help="control periods (1000)")
    ap.add_argument("--reps", type=int, default=5, help="timed batches per process (5)")
    ap.add_argument("--rounds", type=int, default=2, help="process pairs, alternating (2)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    trees = {"before": _worktree(args.before), "after": ROOT}
    best: dict[str, list[float]] = {"before": [], "after": []}
    digests: dict[str, set[str]] = {"before": set(), "after": set()}
    load0 = os.getloadavg()[0]
    for r in range(args.rounds):
        for name in ("before", "after") if r % 2 == 0 else ("after", "before"):
            res = _time(trees[name], args.robots, args.steps, args.reps)
            best[name].append(min(res["times_s"]))  # type: ignore[arg-type]
            digests[name].add(str(res["digest"]))
    work = args.robots * args.steps
    rate = {k: work / statistics.median(v) for k, v in best.items()}
    ratios = [a / b for a, b in zip(best["before"], best["after"], strict=True)]
    report = {
        "before": {"commit": args.before, "tree": str(trees["before"]),
                   "robot_steps_per_s": rate["before"], "best_s": best["before"]},
        "after": {"commit": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short",
                                            "HEAD"], capture_output=True, text=True,
                                           check=True).stdout.strip(),
                  "tree": str(ROOT), "robot_steps_per_s": rate["after"], "best_s": best["after"]},
        "after_over_before": rate["after"] / rate["before"],
        "per_round_after_over_before": ratios,
        "same_metrics": len(digests["before"] | digests["after"]) == 1,
        "robots": args.robots, "steps": args.steps, "reps": args.reps, "rounds": args.rounds,
        "load_before_after": [load0, os.getloadavg()[0]],
    }  # fmt: skip
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"expert-smooth, one batch of {args.robots} robots x {args.steps} periods, one core, "
        f"best of {args.reps} per process, median of {args.rounds} alternating rounds"
    )
    for k in ("before", "after"):
        commit = str(report[k]["commit"])  # type: ignore[index]
        print(
            f"  {k:6} {commit:>10}: {rate[k] / 1e6:7.2f} M robot-steps/s "
            f"(median {statistics.median(best[k]):.3f} s, best {min(best[k]):.3f} s)"
        )
    print(f"  after / before: {report['after_over_before']:.3f} "
          f"(per round {', '.join(f'{x:.3f}' for x in ratios)}; median "
          f"{statistics.median(ratios):.3f})")  # fmt: skip
    print(f"  same metrics bit for bit: {'yes' if report['same_metrics'] else 'NO'}; "
          f"load {load0:.2f} -> {os.getloadavg()[0]:.2f}")  # fmt: skip
    return 0 if report["same_metrics"] else 1


if __name__ == "__main__":
    sys.exit(main())
