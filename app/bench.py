"""`expertpid bench`: throughput of the engine, against references measured in the same run.

The headline times only the engine: N seeded random flights of the expert PID with error-domain
smoothing, S control periods, all robots in one batch (compilation excluded: a warm-up comes
first and is reported apart). Figures are robot-steps per second (one robot through one
control period). Measured apart, each in its own phase:
- the numpy reference (`app.numpy_reference`): the same model as numpy array operations over
  all robots, one Python iteration per period;
- the interpreted reference: the very kernel run by Python (NUMBA_DISABLE_JIT=1, in a
  subprocess), i.e. a plain-Python scalar loop of the same model;
- the single simulation (one robot stepped one period at a time with its record) and the live
  tick (60 active robots of a 64-slot pool, one period with their records), as the server's
  loop steps them;
- peak memory of a batch at 1x and 10x the periods;
- optionally the cold start: `expertpid run --scenario rear` with an empty numba cache.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from dataclasses import replace
from typing import Any

import kb
from app import numpy_reference
from sim.controllers import expert_smooth
from sim.engine import Batch, Case, Pool
from sim.target import random_motion

REFERENCE_SCENARIOS = 8
REFERENCE_STEPS = 250
NUMPY_MAX_SCENARIOS = 10_000
NUMPY_MAX_STEPS = 300
LIVE_SLOTS, LIVE_ROBOTS, LIVE_TICKS = 64, 60, 3000


def _cases(n: int, steps: int) -> list[Case]:
    table = kb.default_document().to_table()
    ctl = expert_smooth(table)
    return [Case(random_motion(i), ctl, seed=i, duration_s=steps * 0.02) for i in range(n)]


def _batch_rate(n: int, steps: int) -> tuple[float, float]:
    batch = Batch(_cases(n, steps))
    t0 = time.perf_counter()
    batch.run(steps, chunk_steps=steps)
    elapsed = time.perf_counter() - t0
    return n * steps / elapsed, elapsed


def _numpy_rate(n: int, steps: int) -> float:
    cases = _cases(n, steps)
    numpy_reference.run(cases, 2)
    t0 = time.perf_counter()
    numpy_reference.run(cases, steps)
    return n * steps / (time.perf_counter() - t0)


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
    for _ in range(steps - 1):
        batch.advance(1, record=True)
    elapsed = time.perf_counter() - t0
    return (steps - 1) / elapsed, 1e6 * elapsed / (steps - 1)


def _live_tick() -> dict[str, Any]:
    """LIVE_ROBOTS running robots in a pool of LIVE_SLOTS, advanced one period with their
    records per call (the server's tick): microseconds per tick, median and 99th percentile."""
    pool = Pool(LIVE_SLOTS)
    for c in _cases(LIVE_ROBOTS, 1):
        pool.add(replace(c, duration_s=math.inf))
    pool.advance(1, record=True)
    times = []
    for _ in range(LIVE_TICKS):
        t0 = time.perf_counter()
        pool.advance(1, record=True)
        times.append(time.perf_counter() - t0)
    times.sort()
    return {
        "slots": LIVE_SLOTS,
        "robots": LIVE_ROBOTS,
        "p50": 1e6 * times[len(times) // 2],
        "p99": 1e6 * times[int(0.99 * len(times))],
    }


def _interpreted_rate() -> float:
    code = (
        "import json, time; from app.bench import _cases; from sim.engine import Batch; "
        f"b = Batch(_cases({REFERENCE_SCENARIOS}, {REFERENCE_STEPS}), parallel=False); "
        "b.advance(5); t = time.perf_counter(); "
        f"b.advance({REFERENCE_STEPS}); "
        f"print(json.dumps({REFERENCE_SCENARIOS} * {REFERENCE_STEPS} "
        "/ (time.perf_counter() - t)))"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], env=env,
                         capture_output=True, text=True, check=True)  # fmt: skip
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def _cold_start_s() -> float:
    """`expertpid run --scenario rear --json` in a fresh process with an empty numba cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "app.cli", "run", "--scenario", "rear", "--json"],
                       env=env, capture_output=True, check=True)  # fmt: skip
        return time.perf_counter() - t0


def run_bench(n_scenarios: int, n_steps: int, cold_start: bool = False) -> dict[str, Any]:
    t0 = time.perf_counter()
    _batch_rate(min(n_scenarios, 256), 10)  # compile, or load the cache
    Batch(_cases(1, 10), parallel=False).advance(2, record=True)
    warmup_s = time.perf_counter() - t0
    rate, elapsed = _batch_rate(n_scenarios, n_steps)
    np_n, np_s = min(n_scenarios, NUMPY_MAX_SCENARIOS), min(n_steps, NUMPY_MAX_STEPS)
    numpy_rate = _numpy_rate(np_n, np_s)
    interpreted = _interpreted_rate()
    single_rate, single_us = _single_rate(min(n_steps, 3000) + 1)
    live = _live_tick()
    short = max(1, n_steps // 10)
    mem_short = _peak_memory(min(n_scenarios, 2000), short)
    mem_long = _peak_memory(min(n_scenarios, 2000), short * 10)
    report: dict[str, Any] = {
        "controller": "expert-smooth",
        "scenario": "random",
        "scenarios": n_scenarios,
        "steps": n_steps,
        "robot_steps_per_s": rate,
        "batch_seconds": elapsed,
        "numpy_reference": f"the same model in numpy, lock step ({np_n} robots x {np_s} steps)",
        "numpy_robot_steps_per_s": numpy_rate,
        "speedup_vs_numpy": rate / numpy_rate,
        "interpreted_reference": "the same kernel interpreted by Python (NUMBA_DISABLE_JIT=1)",
        "interpreted_robot_steps_per_s": interpreted,
        "speedup_vs_interpreted": rate / interpreted,
        "single_robot_steps_per_s": single_rate,
        "single_step_us": single_us,
        "live_tick_us": live,
        "memory_peak_bytes": {f"{short}_steps": mem_short, f"{short * 10}_steps": mem_long},
        "memory_ratio_10x_steps": mem_long / mem_short,
        "cores": os.cpu_count(),
        "warmup_s": warmup_s,
    }
    if cold_start:
        report["cold_start_s"] = _cold_start_s()
    return report


def format_report(r: dict[str, Any]) -> str:
    mem = list(r["memory_peak_bytes"].items())
    live = r["live_tick_us"]
    lines = [
        f"batch engine, {r['controller']} on {r['scenarios']} {r['scenario']} scenarios x "
        f"{r['steps']} steps ({r['cores']} cores)",
        f"  robot_steps_per_s          {r['robot_steps_per_s']:>14,.0f}   "
        f"({r['batch_seconds']:.2f} s)",
        f"  numpy reference            {r['numpy_robot_steps_per_s']:>14,.0f}   "
        f"(engine / numpy {r['speedup_vs_numpy']:.1f} x)",
        f"  interpreted reference      {r['interpreted_robot_steps_per_s']:>14,.0f}   "
        f"(engine / interpreted {r['speedup_vs_interpreted']:,.0f} x)",
        f"  single simulation          {r['single_robot_steps_per_s']:>14,.0f}   "
        f"({r['single_step_us']:.1f} us per step, with its record)",
        f"  live tick, {live['robots']} of {live['slots']} slots  p50 {live['p50']:>8.1f} us   "
        f"p99 {live['p99']:.1f} us (one period, with records)",
        f"  peak memory, {mem[0][0]:>12}  {mem[0][1] / 1e6:>10.1f} MB",
        f"  peak memory, {mem[1][0]:>12}  {mem[1][1] / 1e6:>10.1f} MB   "
        f"(ratio {r['memory_ratio_10x_steps']:.2f} for 10x the steps)",
        f"  warm-up (compile or cache) {r['warmup_s']:>11.1f} s",
    ]
    if "cold_start_s" in r:
        lines.append(f"  cold start (empty cache)   {r['cold_start_s']:>11.1f} s   "
                     "(expertpid run --scenario rear)")  # fmt: skip
    return "\n".join(lines)
