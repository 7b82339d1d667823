"""`expertpid bench`: throughput of the batch engine and of the single-simulation path,
against a reference measured in the same run: the very same kernel interpreted by Python
(numba disabled, in a subprocess), i.e. a plain-Python scalar loop of the same model.

Figures are robot-steps per second (one robot through one control period). Compilation is
excluded (a warm-up run comes first) and reported separately.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tracemalloc
from typing import Any

import kb
from sim.controllers import expert_smooth
from sim.engine import Batch, Case
from sim.target import random_motion

REFERENCE_SCENARIOS = 8
REFERENCE_STEPS = 250


def _cases(n: int, steps: int) -> list[Case]:
    table = kb.default_document().to_table()
    ctl = expert_smooth(table)
    return [Case(random_motion(i), ctl, seed=i, duration_s=steps * 0.02) for i in range(n)]


def _batch_rate(n: int, steps: int) -> tuple[float, float]:
    cases = _cases(n, steps)
    batch = Batch(cases)
    t0 = time.perf_counter()
    batch.run(steps, chunk_steps=steps)
    elapsed = time.perf_counter() - t0
    return n * steps / elapsed, elapsed


def _peak_memory(n: int, steps: int) -> int:
    """Peak bytes allocated while building and running a batch (tracemalloc sees numpy)."""
    tracemalloc.start()
    try:
        Batch(_cases(n, steps)).run(steps, chunk_steps=1000)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _single_rate(steps: int) -> tuple[float, float]:
    """One simulation stepped one control period at a time with its record, as a live
    session is: robot-steps per second and microseconds per step."""
    batch = Batch(_cases(1, steps), parallel=False)
    batch.advance(1, record=True)
    t0 = time.perf_counter()
    for _ in range(steps):
        batch.advance(1, record=True)
    elapsed = time.perf_counter() - t0
    return steps / elapsed, 1e6 * elapsed / steps


def _reference_rate() -> float:
    code = (
        "import json, time; from app.bench import _cases; from sim.engine import Batch; "
        f"b = Batch(_cases({REFERENCE_SCENARIOS}, {REFERENCE_STEPS}), parallel=False); "
        "b.advance(5); t = time.perf_counter(); "
        f"b.advance({REFERENCE_STEPS}); "
        f"print(json.dumps({REFERENCE_SCENARIOS} * {REFERENCE_STEPS} "
        "/ (time.perf_counter() - t)))"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)  # fmt: skip
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def run_bench(n_scenarios: int, n_steps: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    _batch_rate(min(n_scenarios, 256), 10)  # compile, or load the cache
    Batch(_cases(1, 10), parallel=False).advance(2, record=True)
    warmup_s = time.perf_counter() - t0
    rate, elapsed = _batch_rate(n_scenarios, n_steps)
    single_rate, single_us = _single_rate(min(n_steps, 3000))
    reference = _reference_rate()
    short = max(1, n_steps // 10)
    mem_short = _peak_memory(min(n_scenarios, 2000), short)
    mem_long = _peak_memory(min(n_scenarios, 2000), short * 10)
    return {
        "controller": "expert-smooth",
        "scenario": "random",
        "scenarios": n_scenarios,
        "steps": n_steps,
        "robot_steps_per_s": rate,
        "batch_seconds": elapsed,
        "single_robot_steps_per_s": single_rate,
        "single_step_us": single_us,
        "reference": "the same kernel interpreted by Python (NUMBA_DISABLE_JIT=1)",
        "reference_robot_steps_per_s": reference,
        "speedup_vs_reference": rate / reference,
        "single_speedup_vs_reference": single_rate / reference,
        "memory_peak_bytes": {f"{short}_steps": mem_short, f"{short * 10}_steps": mem_long},
        "memory_ratio_10x_steps": mem_long / mem_short,
        "cores": os.cpu_count(),
        "warmup_s": warmup_s,
    }


def format_report(r: dict[str, Any]) -> str:
    mem = list(r["memory_peak_bytes"].items())
    return "\n".join([
        f"batch engine, {r['controller']} on {r['scenarios']} {r['scenario']} scenarios x "
        f"{r['steps']} steps ({r['cores']} cores)",
        f"  robot_steps_per_s          {r['robot_steps_per_s']:>14,.0f}   "
        f"({r['batch_seconds']:.2f} s)",
        f"  single simulation          {r['single_robot_steps_per_s']:>14,.0f}   "
        f"({r['single_step_us']:.1f} us per step, with its record)",
        f"  reference (interpreted)    {r['reference_robot_steps_per_s']:>14,.0f}",
        f"  batch / reference          {r['speedup_vs_reference']:>14,.0f} x",
        f"  single / reference         {r['single_speedup_vs_reference']:>14,.1f} x",
        f"  peak memory, {mem[0][0]:>12}  {mem[0][1] / 1e6:>10.1f} MB",
        f"  peak memory, {mem[1][0]:>12}  {mem[1][1] / 1e6:>10.1f} MB   "
        f"(ratio {r['memory_ratio_10x_steps']:.2f} for 10x the steps)",
        f"  warm-up (compile or cache) {r['warmup_s']:>11.1f} s",
    ])  # fmt: skip
