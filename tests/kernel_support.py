"""The kernel's reference cases: what `tests/test_kernel_reference.py` compares bit for bit
against the values stored in tests/data/kernel_reference.json.

The stored values were computed with the kernel of commit 8197ca7 (before the kernel was
split into small functions). Each case covers one part of the step: noise, latency, substeps,
both smoothing modes, the fixed-gain PID, the arrival radius, a held target moved between
steps, a recorded trajectory, a table swap, a parallel batch over several chunks and the gain
evaluator. A case's values are the hashes of every trace column, of the final state rows and
of the metrics, and the last value of each column in full (so that a failure says by how much
it differs, not only that it does).

Regenerate (only when the model changes on purpose, and say so in the commit):
    .venv/bin/python tests/kernel_support.py --write
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

import kb
from sim import controllers as C
from sim import layout as L
from sim import target
from sim.engine import Batch, Case, GainEvaluator, NoiseParams, Pool
from sim.expert import RuleTable
from sim.metrics import finalize_array

REFERENCE = Path(__file__).parent / "data" / "kernel_reference.json"
TABLE = kb.default_document().to_table()
NOISY = NoiseParams(pose_std_m=0.01, yaw_std_deg=1.0, measurement_rate_hz=25.0,
                    latency_s=0.06, floor_std=0.05)  # fmt: skip
TIME = C.Smoothing(mode="time")
CSV = "t,x,y\n0,1,0\n1.5,1.5,1\n3,0,2\n4,-1,1.5\n"
SMALL = RuleTable(
    distance_thresholds_m=[2.0], distance_above=[False], angle_thresholds_rad=[1.0],
    angle_above=[True], gains=[[[0.5, 0.05, 0.05, 0.3, 0.0, 0.0], [0.9, 0.0, 0.1, 0.1, 0, 0]],
                               [[0.4, 0.1, 0.0, 0.25, 0.02, 0], [0.8, 0.0, 0.0, 0.2, 0, 0.01]]],
    rule_names=("a", "b", "c", "d"),
)  # fmt: skip

Values = dict[str, np.ndarray]


def _recorded(case: Case, steps: int, parallel: bool = False) -> Values:
    batch = Batch([case], parallel=parallel)
    batch.end[0] = steps
    rec = batch.advance(steps, record=True)
    assert rec is not None
    return _values(rec[0], batch.state[:1], batch.clock[:1], case.dt_s)


def _values(rec: np.ndarray, state: np.ndarray, clock: np.ndarray, dt: float) -> Values:
    out = {name: rec[:, i].copy() for i, name in enumerate(L.REC_FIELDS)}
    out["state"] = state[:, : L.N_STATE_PAPER].copy()
    out["clock"] = clock.astype(np.float64)
    out["metrics"] = finalize_array(state, dt)
    return out


def _rear(ctl: C.ControllerSpec, **kw: object) -> Case:
    kw.setdefault("duration_s", 6.0)
    return Case(target.rear(), ctl, **kw)  # type: ignore[arg-type]


def _held_target() -> Values:
    """A UAV dragged by hand: held, moved twice between steps, one period at a time."""
    pool = Pool(2)
    s = pool.add(replace(_rear(C.expert_smooth(TABLE)), duration_s=math.inf))
    pool.add(replace(_rear(C.traditional_pid()), duration_s=math.inf))  # a neighbour
    rows = [pool.advance(40, record=True)[s]]  # type: ignore[index]
    pool.set_target_position(s, 2.0, -1.5)
    rows += [pool.advance(1, record=True)[s] for _ in range(60)]  # type: ignore[index]
    pool.set_target_position(s, -0.5, 2.5)
    rows.append(pool.advance(120, record=True)[s])  # type: ignore[index]
    return _values(np.concatenate(rows), pool.state, pool.clock, pool.dt_s)


def _table_swap() -> Values:
    """Time smoothing across a swap to a table of another shape, and back."""
    pool = Pool(1)
    s = pool.add(replace(_rear(C.expert_smooth(TABLE, TIME)), duration_s=math.inf))
    rows = [pool.advance(80, record=True)[s]]  # type: ignore[index]
    pool.set_table(s, SMALL)
    rows.append(pool.advance(80, record=True)[s])  # type: ignore[index]
    pool.set_table(s, TABLE)
    rows.append(pool.advance(80, record=True)[s])  # type: ignore[index]
    return _values(np.concatenate(rows), pool.state, pool.clock, pool.dt_s)


def _parallel_batch() -> Values:
    """130 robots (three chunks) of three controllers with noise, in one parallel call, each
    for its own duration; no records."""
    ctls = (C.expert_smooth(TABLE), C.expert_smooth(TABLE, TIME), C.expert(TABLE))
    cases = [Case(target.random_motion(i), ctls[i % 3], seed=i, noise=NOISY,
                  duration_s=3.0 + 0.02 * (i % 7)) for i in range(130)]  # fmt: skip
    batch = Batch(cases, parallel=True)
    batch.run(chunk_steps=1000)
    return {"state": batch.state[:, : L.N_STATE_PAPER].copy(),
            "clock": batch.clock.astype(np.float64),
            "metrics": finalize_array(batch.state, batch.dt_s)}  # fmt: skip


def _gain_evaluator() -> Values:
    rng = np.random.default_rng(7)
    gains = np.clip(TABLE.gains[None] * rng.uniform(0.5, 1.5, (3, 3, 3, 6)), 0.0, 100.0)
    cases = [
        _rear(C.expert_smooth(TABLE), duration_s=4.0),
        Case(target.random_motion(1), C.expert(TABLE), duration_s=3.0, seed=1, noise=NOISY),
    ]
    got = GainEvaluator(cases, parallel=False, chunk_steps=70)(gains)
    return {"metrics": got.reshape(-1, got.shape[-1])}


CASES: dict[str, Callable[[], Values]] = {
    "pid_rear": lambda: _recorded(_rear(C.traditional_pid()), 300),
    "pid_line_on_track": lambda: _recorded(Case(target.line(), C.traditional_pid()), 250),
    "expert_rear": lambda: _recorded(_rear(C.expert(TABLE)), 300),
    "smooth_error_random": lambda: _recorded(
        Case(target.random_motion(5, lead_m=4.0), C.expert_smooth(TABLE),
             seed=5), 500),
    "smooth_error_rear_noise": lambda: _recorded(
        _rear(C.expert_smooth(TABLE), noise=NOISY, seed=4), 300),
    "pid_hold_settles": lambda: _recorded(
        Case(target.hold(1.0, 0.5), C.traditional_pid(), duration_s=8.0), 400),
    "smooth_time_noise_substeps": lambda: _recorded(
        _rear(C.expert_smooth(TABLE, TIME), noise=NOISY, seed=3, substeps=2), 300),
    "pid_circle_latency_substeps": lambda: _recorded(
        Case(target.circle(), C.traditional_pid(), noise=NoiseParams(latency_s=0.1),
             substeps=4), 250),
    "arrival_radius_noise": lambda: _recorded(
        _rear(C.expert_smooth(TABLE, arrival_radius_m=0.3), duration_s=10.0, seed=11,
              noise=NoiseParams(pose_std_m=0.02, yaw_std_deg=2.0)), 500),
    "recorded_csv": lambda: _recorded(
        Case(target.parse_trajectory_csv(CSV, "flight.csv"), C.expert_smooth(TABLE),
             formation_offset_m=(0.3, -0.2), start=(0.5, 0.2, 0.3)), 300),
    "lateral_small_table_time": lambda: _recorded(
        Case(target.lateral(), C.expert_smooth(SMALL, C.Smoothing(mode="time", window_s=0.3)),
             noise=NoiseParams(floor_std=0.1), seed=2), 250),
    "held_target": _held_target,
    "table_swap_time": _table_swap,
    "parallel_batch": _parallel_batch,
    "gain_evaluator": _gain_evaluator,
}  # fmt: skip


def digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype="<f8").tobytes()).hexdigest()[:20]


def summary(values: Values) -> dict[str, str]:
    """Per array: "hash shape last-value" (the last value as repr: exact)."""
    return {name: f"{digest(a)} {'x'.join(map(str, a.shape))} {float(a.flat[-1])!r}"
            for name, a in values.items()}  # fmt: skip


def compute_all() -> dict[str, dict[str, str]]:
    return {name: summary(make()) for name, make in CASES.items()}


def dump(reference: dict[str, dict[str, str]]) -> str:
    """One line per array, cases in order: small diffs when a case is added."""
    lines = ["{"]
    for i, (case, arrays) in enumerate(reference.items()):
        lines.append(f" {json.dumps(case)}: {{")
        items = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in arrays.items()]
        lines.append(",\n".join(items))
        lines.append(" }" + ("," if i < len(reference) - 1 else ""))
    lines.append("}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: tests/kernel_support.py --write  (recompute the stored reference)")
    REFERENCE.parent.mkdir(exist_ok=True)
    REFERENCE.write_text(dump(compute_all()))
    print(f"wrote {REFERENCE}")
