"""`scripts/bench-kernel`: today's kernel (sim.kernel) against the kernel of commit 8197ca7
(app/bench_reference), in one process, on the very same packed robots, alternating.

Shapes (each timed call runs only the kernel, from the same initial state):
- batch-serial: the bench's cases (expert PID with error-domain smoothing on seeded random
  flights), 2,000 robots x 1,000 periods, advance_serial;
- batch-parallel: the same cases, 10,000 robots x 1,000 periods, advance_parallel;
- mixed-serial: 640 robots of every controller and smoothing, with noise, latency and two
  substeps, x 1,000 periods, advance_serial;
- live-tick: 60 running robots of a 64-slot pool, one period with records per call, as the
  server's tick (microseconds per call, the median of 500 calls).
Each repetition runs every shape with both kernels, the order swapped every other repetition
(old-new, new-old, ...), and checks that both ended in the same state bit for bit. Reported:
the median of each kernel's figures and the median (min-max) of the per-repetition ratios
new / old, with the machine's load before and after. Not a test: figures for docs/speed.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from app.bench import _cases
from app.bench_reference import kernel as old_kernel
from app.bench_reference import layout as old_layout
from sim import controllers as C
from sim import kernel as new_kernel
from sim import layout as L
from sim import target
from sim.engine import Batch, Case, NoiseParams, Pool

KERNELS = {"old": old_kernel, "new": new_kernel}


def _check_layout() -> None:
    """The old kernel reads the arrays with its own column numbers: they must still be sim's.
    The arrays may have grown (the related work's columns are appended after the paper's)."""
    moved = [name for name, v in vars(old_layout).items() if name.isupper()
             and getattr(L, name, v) != v
             and not (name.startswith("N_") and getattr(L, name, v) >= v)]  # fmt: skip
    if moved:
        raise SystemExit(f"sim.layout moved {', '.join(moved)} since 8197ca7: this A/B no "
                         "longer applies (the reference kernel reads the old columns)")  # fmt: skip


def _mixed(n: int, steps: int) -> list[Case]:
    table = _cases(1, 1)[0].controller.table
    noise = NoiseParams(pose_std_m=0.01, yaw_std_deg=1.0, measurement_rate_hz=25.0,
                        latency_s=0.06, floor_std=0.05)  # fmt: skip
    ctls = (C.traditional_pid(), C.expert(table), C.expert_smooth(table),
            C.expert_smooth(table, C.Smoothing(mode="time")))  # fmt: skip
    return [Case(target.random_motion(i), ctls[i % 4], seed=i, noise=noise, substeps=2,
                 duration_s=steps * 0.02) for i in range(n)]  # fmt: skip


class Shape:
    """Packed robots and one timed kernel call on them, restartable from the same state."""

    def __init__(self, name: str, pool: Pool, steps: int, parallel: bool, calls: int = 1):
        self.name, self.pool, self.parallel, self.calls = name, pool, parallel, calls
        self.state0, self.clock0 = pool.state.copy(), pool.clock.copy()
        self.todo = pool.todo(steps)
        self.rec = np.empty((pool.capacity, 1 if calls > 1 else 0, L.N_REC))
        self.robot_steps = int(self.todo.sum()) * calls

    def run(self, kernel: Any) -> tuple[float, np.ndarray]:
        """Seconds for the calls (per call for a tick), and the final state."""
        self.pool.state[:] = self.state0
        self.pool.clock[:] = self.clock0
        fn = kernel.advance_parallel if self.parallel else kernel.advance_serial
        world = self.pool.world()
        times = []
        for _ in range(self.calls):
            t0 = time.perf_counter()
            fn(self.pool.dt_s, self.todo, self.rec, *world)
            times.append(time.perf_counter() - t0)
        elapsed = statistics.median(times) if self.calls > 1 else times[0]
        return elapsed, self.pool.state.copy()

    def figure(self, elapsed: float) -> float:
        """Robot-steps per second, or microseconds per call for a tick."""
        if self.calls > 1:
            return 1e6 * elapsed
        return self.robot_steps / elapsed


def _shapes(scale: float) -> list[Shape]:
    def size(n: int) -> int:
        return max(1, round(n * scale))

    steps = size(1000)
    live = Pool(64)
    for c in _cases(60, 1):
        live.add(replace(c, duration_s=math.inf))
    return [
        Shape("batch-serial", Batch(_cases(size(2000), steps)), steps, parallel=False),
        Shape("batch-parallel", Batch(_cases(size(10_000), steps)), steps, parallel=True),
        Shape("mixed-serial", Batch(_mixed(size(640), steps)), steps, parallel=False),
        Shape("live-tick", live, 1, parallel=False, calls=500),
    ]


def _load() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def run(reps: int, scale: float) -> dict[str, Any]:
    _check_layout()
    shapes = _shapes(scale)
    load_before = _load()
    for shape in shapes:  # compile, or load the caches
        for k in KERNELS.values():
            shape.run(k)
    figures: dict[str, dict[str, list[float]]] = {s.name: {"old": [], "new": []} for s in shapes}
    for r in range(reps):
        order = ("old", "new") if r % 2 == 0 else ("new", "old")
        for shape in shapes:
            end: dict[str, np.ndarray] = {}
            for name in order:
                elapsed, end[name] = shape.run(KERNELS[name])
                figures[shape.name][name].append(shape.figure(elapsed))
            paper = slice(0, old_layout.N_STATE)  # the columns the old kernel knows
            if not np.array_equal(end["old"][:, paper], end["new"][:, paper]):
                raise SystemExit(f"{shape.name}: the two kernels ended in different states")
    out: dict[str, Any] = {"reps": reps, "scale": scale, "cores": os.cpu_count(),
                           "load_before": load_before, "load_after": _load(),
                           "shapes": {}}  # fmt: skip
    for shape in shapes:
        f = figures[shape.name]
        tick = shape.calls > 1
        ratios = [(o / n) if tick else (n / o) for o, n in zip(f["old"], f["new"], strict=True)]
        out["shapes"][shape.name] = {
            "unit": "us per call" if tick else "robot-steps/s",
            "robot_steps": shape.robot_steps,
            "old": statistics.median(f["old"]),
            "new": statistics.median(f["new"]),
            "speed_ratio_new_over_old": statistics.median(ratios),
            "ratio_min": min(ratios),
            "ratio_max": max(ratios),
            "old_all": f["old"],
            "new_all": f["new"],
        }
    return out


def format_report(r: dict[str, Any]) -> str:
    lines = [f"kernel A/B: sim.kernel (new) against 8197ca7's (old), {r['reps']} alternating "
             f"repetitions, {r['cores']} cores, load {r['load_before']} -> {r['load_after']}",
             "  the same final state bit for bit in every repetition",
             f"  {'shape':<16}{'old':>16}{'new':>16}   new/old speed, median (min-max)",
             ]  # fmt: skip
    for name, s in r["shapes"].items():
        fmt: Callable[[float], str] = (lambda v: f"{v:>13.1f} us") if s["unit"] != (
            "robot-steps/s") else (lambda v: f"{v / 1e6:>12.2f} M/s")  # fmt: skip
        lines.append(f"  {name:<16}{fmt(s['old']):>16}{fmt(s['new']):>16}   "
                     f"{s['speed_ratio_new_over_old']:.3f} ({s['ratio_min']:.3f}-"
                     f"{s['ratio_max']:.3f})")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=8, help="alternating repetitions (default 8)")
    ap.add_argument("--scale", type=float, default=1.0, help="robots and periods x this")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args()
    if a.reps < 1 or not 0.0 < a.scale <= 10.0:
        ap.error("--reps must be >= 1 and --scale in (0, 10]")
    report = run(a.reps, a.scale)
    print(json.dumps(report, indent=1) if a.json else format_report(report))


if __name__ == "__main__":
    main()
